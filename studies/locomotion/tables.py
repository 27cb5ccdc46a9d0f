"""The locomotion study's tables (docs/DESIGN.md §5): the rliable aggregates, the power rows and the
headline, from the finished runs' summaries. No JAX, no pyplot."""

from __future__ import annotations

import dataclasses

import numpy as np

from studies.locomotion.config import POWER_EFFECTS, Run
from studies.runtime.contract import format_value, listing
from studies.runtime.stats import (iqm_interval, mean_over_runs, probability_of_improvement_interval,
                                   seeds_for_paired_power, seeds_for_power, stratified_bootstrap)


def run_fields(run: Run) -> dict:
    return dataclasses.asdict(run)


def headline(tables) -> dict[str, float]:
    """``final_return <critic>``: the mean final return over the seeds (and runs) of each critic, from
    ``runs.csv`` (``final_return <env> noise <noise> <critic>`` when the grid has several cells)."""
    rows = list(tables["runs"])
    several = len({(r["env"], r["noise"]) for r in rows}) > 1
    groups: dict[str, list[float]] = {}
    for r in rows:
        name = f"{r['env']} noise {format_value(float(r['noise']))} {r['critic']}" if several else r["critic"]
        groups.setdefault(f"final_return {name}", []).append(float(r["final_return"]))
    return {k: sum(v) / len(v) for k, v in groups.items()}


def headline_sentence(tables) -> str:
    """The demo's headline: the final episodic return of each critic (mean over its seeds) per
    environment and process noise, from ``runs.csv``."""
    rows = list(tables["runs"])
    parts = []
    for env, noise in dict.fromkeys((r["env"], r["noise"]) for r in rows):
        cell = [r for r in rows if (r["env"], r["noise"]) == (env, noise)]
        finals = {c: [float(r["final_return"]) for r in cell if r["critic"] == c] for c in dict.fromkeys(r["critic"] for r in cell)}
        returns = listing([f"{format_value(sum(v) / len(v), 3)} with {c}" for c, v in finals.items()])
        parts.append(f"{returns} on {env} (process noise {format_value(float(noise))})")
    seeds = max((len({r["seed"] for r in rows if r["critic"] == c}) for c in {r["critic"] for r in rows}), default=0)
    return f"PPO's final episodic return (mean of {seeds} seeds) is {'; '.join(parts)}."


def power_rows(runs: list[Run], done: dict) -> list[dict]:
    """Per (env, noise) with a TD run and ≥ 2 seeds: from the AUC's standard deviation pooled over the
    cell's paper-variant critics, the seeds per critic that a two-sided two-sample t-test at α = 0.05
    needs to detect an AUC difference of each fraction in POWER_EFFECTS of TD's mean AUC at 80 %
    power (studies.runtime.stats.seeds_for_power). One row per (env, noise, effect)."""
    rows = []
    main = [c for c in runs if c.is_paper and c.key in done]
    for env, noise in sorted({(c.env, c.noise) for c in main}):
        cell = [c for c in main if (c.env, c.noise) == (env, noise)]
        td = next((c for c in cell if c.critic == "td"), None)
        aucs = [np.asarray(done[c.key]["auc"], float) for c in cell]
        dof = sum(a.size - 1 for a in aucs)
        if td is None or dof < 1:
            continue
        sd = float(np.sqrt(sum(((a - a.mean()) ** 2).sum() for a in aucs) / dof))
        td_mean = float(np.mean(done[td.key]["auc"]))
        for effect in POWER_EFFECTS:
            n = seeds_for_power(sd, effect * abs(td_mean)) if sd > 0 else 2
            rows.append({"env": env, "noise": noise, "td_mean_auc": td_mean, "pooled_sd_auc": sd,
                         "critics_pooled": len(cell), "effect": effect, "seeds_needed": n})
    return rows


def paired_power_rows(runs: list[Run], done: dict) -> list[dict]:
    """The power rows for the grid's own, paired design: seed k of every run shares seed k's keys (one
    ``--seed``), so a critic is compared with TD seed by seed. Per (env, noise) with a TD run and at least
    one other paper-variant critic with ≥ 2 seeds: the standard deviation of the paired log-ratios
    log(AUC_critic,k / AUC_TD,k), pooled over the cell's critics (each centred on its own mean; degrees of
    freedom Σ(n_c − 1)), and the pairs a two-sided paired t-test at α = 0.05 needs to detect a ratio of
    1 + effect (log(1 + effect) on the log scale) with 80 % power, for each effect in POWER_EFFECTS
    (studies.runtime.stats.seeds_for_paired_power). Where an AUC of the cell is ≤ 0 (no logarithm):
    the paired differences' sd and a difference of effect·|TD mean AUC| (``scale`` "difference").
    Pairs are seeds 0..n−1 of both runs (the per-seed lists are in seed order). One row per
    (env, noise, effect)."""
    rows = []
    main = [c for c in runs if c.is_paper and "auc" in done.get(c.key, {})]
    for env, noise in sorted({(c.env, c.noise) for c in main}):
        cell = [c for c in main if (c.env, c.noise) == (env, noise)]
        td = next((c for c in cell if c.critic == "td"), None)
        if td is None:
            continue
        base = np.asarray(done[td.key]["auc"], float)
        others = [np.asarray(done[c.key]["auc"], float) for c in cell if c is not td]
        pairs = [(a[:n], base[:n]) for a in others for n in [min(a.size, base.size)] if n >= 2]
        if not pairs:
            continue
        positive = all(np.all(a > 0) and np.all(b > 0) for a, b in pairs)
        diffs = [np.log(a) - np.log(b) if positive else a - b for a, b in pairs]
        dof = sum(d.size - 1 for d in diffs)
        sd = float(np.sqrt(sum(((d - d.mean()) ** 2).sum() for d in diffs) / dof))
        td_mean = float(np.mean(base))
        for effect in POWER_EFFECTS:
            target = np.log1p(effect) if positive else effect * abs(td_mean)
            n = seeds_for_paired_power(sd, target) if sd > 0 else 2
            rows.append({"env": env, "noise": noise, "scale": "log-ratio" if positive else "difference",
                         "paired_sd": sd, "critics_paired": len(pairs), "pairs_per_critic": min(d.size for d in diffs),
                         "effect": effect, "pairs_needed": n})
    return rows


AGGREGATE_COLUMNS = ("env", "noise", "critic", "quantity", "seeds", "iqm", "iqm_low", "iqm_high", "mean", "mean_low",
                     "mean_high", "p_improvement", "p_improvement_low", "p_improvement_high")
"""The columns of ``aggregates.csv``."""


def aggregate_rows(runs: list[Run], done: dict) -> list[dict]:
    """Few-seed aggregates per (env, noise) of the paper-variant runs (studies.runtime.stats, rliable's
    estimators): for every critic the IQM and the mean of the final return and of the AUC with 95 %
    percentile stratified-bootstrap intervals (with 3 seeds these cover about 75 %, not 95 %:
    tests/studies/test_stats.py measures it); for every β critic the probability that its AUC (and
    final return) beats TD's, with its interval (unpaired, rliable's definition). ``seeds``: the
    finite seeds the estimators used. One tidy row per (env, noise, critic, quantity)."""
    rows = []
    main = [c for c in runs if c.is_paper and c.key in done]
    for env, noise in sorted({(c.env, c.noise) for c in main}):
        cell = [c for c in main if (c.env, c.noise) == (env, noise)]
        td = next((c for c in cell if c.critic == "td"), None)
        for c in cell:
            for quantity in ("final_return", "auc"):
                x = np.asarray(done[c.key][quantity], float)
                if not np.isfinite(x).any():  # every seed diverged before it had a value: no aggregate
                    rows.append({**dict.fromkeys(AGGREGATE_COLUMNS, float("nan")), "env": env, "noise": noise,
                                 "critic": c.critic, "quantity": quantity, "seeds": 0})
                    continue
                iq = iqm_interval(x)  # one task: the runs (seeds) of this cell, NaN seeds dropped
                mean = stratified_bootstrap(mean_over_runs, x)
                row = {"env": env, "noise": noise, "critic": c.critic, "quantity": quantity, "seeds": iq.n,
                       "iqm": iq.estimate, "iqm_low": iq.low, "iqm_high": iq.high,
                       "mean": mean.estimate, "mean_low": mean.low, "mean_high": mean.high,
                       "p_improvement": float("nan"), "p_improvement_low": float("nan"),
                       "p_improvement_high": float("nan")}
                x_td = np.asarray(done[td.key][quantity], float) if td is not None else None
                if c.critic != "td" and x_td is not None and np.isfinite(x_td).any():
                    p = probability_of_improvement_interval(x, x_td)
                    row.update(p_improvement=p.estimate, p_improvement_low=p.low, p_improvement_high=p.high)
                rows.append(row)
    return rows


__all__ = ["AGGREGATE_COLUMNS", "aggregate_rows", "headline", "headline_sentence", "paired_power_rows", "power_rows",
           "run_fields"]
