"""The critic-accuracy column of the locomotion study (`rl.critic_accuracy` on Brax) and its figure.

With ``critic_accuracy_every = K > 0`` every run of the grid checks its critics every K chunks
against Monte-Carlo values of the current policy (`rl.critic_accuracy`: M states, R rollouts each,
fresh process noise, horizon H with γ_d^H ≤ 10⁻³), and, with ``eval_every > 0``, plays evaluation
episodes of the deterministic policy (`rl.eval_episodes`). The per-seed columns sit in the runs'
``returns_seed<k>.csv``; from them:

- :func:`seed_accuracy` (into ``run.json``, and again from the CSVs when the study renders): per
  seed, the relative error ‖V − V_MC‖/‖V_MC‖ at the last evaluation (``mc_relative_final``) and
  averaged over all evaluations (``mc_relative_mean``), the error beyond the Monte-Carlo noise
  (``mc_beyond_noise_final``, `rl.critic_accuracy.beyond_noise`: an estimate of ‖V − V^π‖/‖V^π‖,
  NaN for a seed inside its floor), the RMSE in reward units and its noise floor (runs recorded
  before issue 28 lack them: NaN), the bias and the rank correlation at the last one, the
  Monte-Carlo noise floor ‖s.e.‖/‖V_MC‖, and the last deterministic evaluation return;
- :func:`accuracy_rows` → ``critic_accuracy.csv``: one row per run with 95 % intervals over seeds
  (the errors and the noise floor: geometric mean, log-scale t interval,
  `studies.runtime.stats.log_interval`; the rank correlation: Fisher z,
  `studies.runtime.stats.fisher_z_interval`; the bias and the return: Student t) and, for the β
  critics, the ratio to TD's error (``ratio_td``) and to TD's error beyond noise (``ratio_td_bn``):
  seed k of every critic shares seed k's keys (`rl.ppo.Trainer.seed_keys` of the same ``--seed``),
  so these are paired log-ratios (`studies.runtime.stats.paired_log_ratio_interval`), the ratio of
  the geometric means. Their family is every such ratio of the table (``family`` rows × 2): the
  intervals are Bonferroni at 1 − 0.05/family and ``*_p_holm`` are Holm-adjusted p-values over it.
  A seed inside its floor is NaN in every beyond-noise column (dropped from the geometric mean and,
  pairwise, from the ratio; counted in ``inside_floor``);
- :func:`accuracy_curve_rows` → ``accuracy_curves.csv``: the relative error against environment steps,
  mean and std over seeds per run at the checks every seed made; `studies.locomotion.render` draws
  ``critic_accuracy.png``/``.pdf`` and the summary section from these two tables.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from rl.critic_accuracy import beyond_noise, beyond_noise_rmse
from studies.runtime import rungrid
from studies.runtime.stats import fisher_z_interval, holm, log_interval, mean_interval, paired_log_ratio_interval

#: run.json fields of :func:`seed_accuracy` (lists over seeds).
FIELDS = ("mc_relative_final", "mc_relative_mean", "mc_beyond_noise_final", "mc_rmse_final",
          "mc_rmse_beyond_noise_final", "mc_bias_final", "mc_spearman_final", "mc_relative_se_final",
          "eval_return_final")
#: The fields that cannot be negative: geometric mean and a log-scale interval (a Student interval of
#: three seeds reached below 0). Spearman: Fisher z. The others (bias, evaluation return): Student t.
NON_NEGATIVE = ("mc_relative_final", "mc_relative_mean", "mc_beyond_noise_final", "mc_rmse_final",
                "mc_rmse_beyond_noise_final", "mc_relative_se_final")
#: The β-vs-TD ratios of :func:`accuracy_rows`: column prefix → the per-seed field compared.
RATIOS = {"ratio_td": "mc_relative_final", "ratio_td_bn": "mc_beyond_noise_final"}
#: The significance level of the family of ratios.
ALPHA = 0.05


def _seed_curves(d: Path) -> dict[str, np.ndarray]:
    """{"x", column: (seeds, P)} of a run folder's per-seed CSVs; {} when it has none."""
    return rungrid.read_seed_curves(d) if rungrid.seed_files(d) else {}


def _last(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite[-1]) if finite.size else math.nan


def seed_accuracy(d: Path) -> dict[str, list[float]]:
    """The :data:`FIELDS` of a run folder, one value per seed; {} when the run recorded none."""
    c = _seed_curves(d)
    if "critic_mc_relative" not in c and "eval_return" not in c:
        return {}
    seeds = len(next(v for k, v in c.items() if k != "x"))
    nan = np.full((seeds, 1), math.nan)
    rel = c.get("critic_mc_relative", nan)
    last = {name: [_last(c.get(f"critic_mc_{name}", nan)[k]) for k in range(seeds)]
            for name in ("relative", "relative_se", "rmse", "rmse_se", "bias", "spearman")}
    out: dict[str, list[float]] = {
        "mc_relative_final": last["relative"],
        "mc_relative_mean": [float(np.nanmean(rel[k])) if np.isfinite(rel[k]).any() else math.nan
                             for k in range(seeds)],
        "mc_beyond_noise_final": [float(beyond_noise(r, f)) for r, f in zip(last["relative"], last["relative_se"])],
        "mc_rmse_final": last["rmse"],
        "mc_rmse_beyond_noise_final": [float(beyond_noise_rmse(r, f)) for r, f in zip(last["rmse"], last["rmse_se"])],
        "mc_bias_final": last["bias"], "mc_spearman_final": last["spearman"],
        "mc_relative_se_final": last["relative_se"],
        "eval_return_final": [_last(c.get("eval_return", nan)[k]) for k in range(seeds)]}
    return out


def _interval(name: str, values: np.ndarray):
    if name in NON_NEGATIVE:
        return log_interval(values)
    return fisher_z_interval(values) if name == "mc_spearman_final" else mean_interval(values)


def _td_of(run, runs, done):
    return next((r for r in runs if (r.env, r.noise, r.critic, r.noise_target) ==
                 (run.env, run.noise, "td", run.noise_target) and r.key in done), None)


def accuracy_rows(runs, done: dict) -> list[dict]:
    """One row per finished run that recorded the critic's accuracy (module doc)."""
    rows, compared = [], []
    for run in runs:
        s = done.get(run.key, {})
        if not np.isfinite(np.asarray(s.get("mc_relative_final", [math.nan]), float)).any():
            continue
        row = {"env": run.env, "noise": run.noise, "critic": run.critic, "run": run.key}
        for name in FIELDS:
            values = np.asarray(s.get(name, [math.nan]), float)
            iv = _interval(name, values[np.isfinite(values)])
            row.update({name: iv.mean, f"{name}_low": iv.low, f"{name}_high": iv.high})
        rel = np.asarray(s["mc_relative_final"], float)
        row["seeds"] = int(np.isfinite(rel).sum())
        row["inside_floor"] = int((np.isfinite(rel) & ~np.isfinite(np.asarray(s["mc_beyond_noise_final"], float))).sum())
        td = _td_of(run, runs, done)
        for prefix in RATIOS:
            row.update({prefix: math.nan, f"{prefix}_low": math.nan, f"{prefix}_high": math.nan,
                        f"{prefix}_n": 0, f"{prefix}_p": math.nan, f"{prefix}_p_holm": math.nan})
        if td is not None and run.critic != "td" and "mc_relative_final" in done[td.key]:
            compared.append(row)
            row["_pairs"] = {prefix: (s[field], done[td.key][field]) for prefix, field in RATIOS.items()}
        rows.append(row)
    family = len(compared) * len(RATIOS)
    for row in compared:
        for prefix, (x, y) in row.pop("_pairs").items():
            iv = paired_log_ratio_interval(x, y, 1 - ALPHA, family_size=family)
            row.update({prefix: iv.effect, f"{prefix}_low": iv.low, f"{prefix}_high": iv.high, f"{prefix}_n": iv.n,
                        f"{prefix}_p": iv.p})
    p = [row[f"{prefix}_p"] for row in compared for prefix in RATIOS]
    for (row, prefix), q in zip(((row, prefix) for row in compared for prefix in RATIOS), holm(p)):
        row[f"{prefix}_p_holm"] = float(q)
    for row in rows:
        row["family"] = family
    return rows


def accuracy_curve_rows(out: Path, runs) -> list[dict]:
    """Per run that recorded the check: at every x where every seed has it, the mean and std over seeds
    of the critic's relative error (one row per run and x)."""
    rows = []
    for run in runs:
        c = _seed_curves(rungrid.run_dir(out, run))
        if "critic_mc_relative" not in c:
            continue
        ys = c["critic_mc_relative"]
        keep = np.isfinite(ys).all(axis=0)
        for x, m, s in zip(c["x"][keep], ys[:, keep].mean(axis=0), ys[:, keep].std(axis=0)):
            rows.append({**dataclasses.asdict(run), "x": float(x), "mean": float(m), "std": float(s)})
    return rows


__all__ = ["ALPHA", "FIELDS", "RATIOS", "accuracy_curve_rows", "accuracy_rows", "seed_accuracy"]
