"""The critic-accuracy column of the locomotion study (`rl.critic_accuracy` on Brax) and its figure.

With ``critic_accuracy_every = K > 0`` every run of the grid checks its critics every K chunks
against Monte-Carlo values of the current policy (`rl.critic_accuracy`: M states, R rollouts each,
fresh process noise, horizon H with γ_d^H ≤ 10⁻³), and, with ``eval_every > 0``, plays evaluation
episodes of the deterministic policy (`rl.eval_episodes`). The per-seed columns sit in the runs'
``returns_seed<k>.csv``; from them:

- :func:`seed_accuracy` (into ``run.json``): per seed, the relative error ‖V − V_MC‖/‖V_MC‖ at the
  last evaluation (``mc_relative_final``) and averaged over all evaluations (``mc_relative_mean``),
  the bias and the rank correlation at the last one, the Monte-Carlo noise floor
  ‖s.e.‖/‖V_MC‖, and the last deterministic evaluation return;
- :func:`accuracy_rows` → ``critic_accuracy.csv``: one row per run with 95 % intervals over seeds
  (the relative errors and the noise floor: geometric mean, log-scale interval,
  `studies.runtime.stats.log_interval`; the bias, the rank correlation and the return: Student t,
  `studies.runtime.stats.mean_interval`) and, for the β critics, the Welch interval of the difference to
  TD's mean relative error;
- :func:`accuracy_curve_rows` → ``accuracy_curves.csv``: the relative error against environment steps,
  mean and std over seeds per run at the checks every seed made; `studies.locomotion.render` draws
  ``critic_accuracy.png``/``.pdf`` and the summary section from these two tables.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from studies.runtime import rungrid
from studies.runtime.stats import difference_interval, log_interval, mean_interval

#: run.json fields of :func:`seed_accuracy` (lists over seeds).
FIELDS = ("mc_relative_final", "mc_relative_mean", "mc_bias_final", "mc_spearman_final", "mc_relative_se_final",
          "eval_return_final")
#: The fields that cannot be negative: geometric mean and a log-scale interval (a Student interval of
#: three seeds reached below 0). The others (bias, Spearman, evaluation return): Student t.
NON_NEGATIVE = ("mc_relative_final", "mc_relative_mean", "mc_relative_se_final")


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
    out: dict[str, list[float]] = {k: [] for k in FIELDS}
    for k in range(seeds):
        values = {"mc_relative_final": _last(rel[k]),
                  "mc_relative_mean": float(np.nanmean(rel[k])) if np.isfinite(rel[k]).any() else math.nan,
                  "mc_bias_final": _last(c.get("critic_mc_bias", nan)[k]),
                  "mc_spearman_final": _last(c.get("critic_mc_spearman", nan)[k]),
                  "mc_relative_se_final": _last(c.get("critic_mc_relative_se", nan)[k]),
                  "eval_return_final": _last(c.get("eval_return", nan)[k])}
        for name, v in values.items():
            out[name].append(v)
    return out


def accuracy_rows(runs, done: dict) -> list[dict]:
    """One row per finished run that recorded the critic's accuracy (module doc)."""
    rows = []
    for run in runs:
        s = done.get(run.key, {})
        if not np.isfinite(np.asarray(s.get("mc_relative_final", [math.nan]), float)).any():
            continue
        row = {"env": run.env, "noise": run.noise, "critic": run.critic, "run": run.key}
        for name in FIELDS:
            values = np.asarray(s[name], float)[np.isfinite(np.asarray(s[name], float))]
            iv = log_interval(values) if name in NON_NEGATIVE else mean_interval(values)
            row.update({name: iv.mean, f"{name}_low": iv.low, f"{name}_high": iv.high})
        td = next((r for r in runs if (r.env, r.noise, r.critic, r.noise_target) ==
                   (run.env, run.noise, "td", run.noise_target) and r.key in done), None)
        if td is not None and run.critic != "td" and "mc_relative_final" in done[td.key]:
            dif = difference_interval(s["mc_relative_final"], done[td.key]["mc_relative_final"])
            row.update(diff_td=dif.mean, diff_td_low=dif.low, diff_td_high=dif.high)
        else:
            row.update(diff_td=math.nan, diff_td_low=math.nan, diff_td_high=math.nan)
        rows.append(row)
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


__all__ = ["FIELDS", "accuracy_curve_rows", "accuracy_rows", "seed_accuracy"]
