"""The value-error study's tables (docs/DESIGN.md §5): pure functions of the fitted rows (the summary,
the value curves, the comparison with the prediction) and the headline. No JAX, no pyplot."""

from __future__ import annotations

import math

import numpy as np

from studies.runtime.contract import format_value, listing
from studies.runtime.figures import value_points
from studies.runtime.stats import holm, log_interval, paired_log_ratio_interval
from studies.runtime.values import COLUMNS
from studies.value_error.config import ValueErrorConfig, beta_of, cell_key


def summarise(cells: list[dict], rows: list[dict]) -> list[dict]:
    """One row per cell: its seeds' geometric mean and 95 % log-scale interval of every COLUMNS metric."""
    by_key: dict[tuple, list[dict]] = {}
    for r in rows:
        by_key.setdefault((r["problem"], r["loss"], r["beta"] if r["beta"] != "" else None, r["dt"], r["noise"],
                           r["n_paths"]), []).append(r)
    out = []
    for c in cells:
        rs = by_key[cell_key(c)]
        row = dict(problem=c["problem"], sweep=c["sweep"], loss=c["loss"],
                   beta=c["beta"] if c["beta"] is not None else "", dt=c["dt"], noise=c["noise"],
                   n_paths=c["n_paths"], n_transitions=rs[0]["n_transitions"], n_seeds=len(rs))
        for col in COLUMNS:
            i = log_interval([r[col] for r in rs])
            row.update({f"{col}_gmean": i.mean, f"{col}_low": i.low, f"{col}_high": i.high})
        out.append(row)
    return out


#: Family-wise level of the variant-against-TD comparisons (:func:`td_comparisons`).
ALPHA = 0.05

#: The metric the variant-against-TD comparisons are made on.
COMPARED_METRIC = "relative_grid"

PAIRING = ("seed k of every loss is fitted from the same key, PRNGKey(k) (rl.evaluation.fit_grid): the same "
           "initial states, the same simulated transitions (a loss that draws a second successor draws it from "
           "its own fold of the key and leaves the first stream unchanged, hjb_toolkit.simulate.make_kernel), "
           "the same network initialisation and the same minibatch indices; so the seeds are paired")
"""Why the comparisons are paired (stated in summary.md)."""


def _setting_of(r) -> tuple:
    return (r["problem"], r["loss"], r["beta"] if r["beta"] not in ("", None) else "", r["dt"], r["noise"],
            r["n_paths"])


def _by_seed(rows, metric: str) -> dict[tuple, dict[int, float]]:
    """{setting: {seed: metric}} of the per-seed rows."""
    out: dict[tuple, dict[int, float]] = {}
    for r in rows:
        out.setdefault(_setting_of(r), {})[int(r["seed"])] = float(r[metric])
    return out


def td_comparisons(summary, rows, metric: str = COMPARED_METRIC, alpha: float = ALPHA) -> list[dict]:
    """Every variant against TD at the same setting (problem, Δt, noise, paths; each setting once; the β
    sweep has no TD), as the ratio of geometric means of ``metric`` over seeds paired by seed
    (:data:`PAIRING`): exp(mean_k log(e_k^variant / e_k^TD)), with the paired t interval on the
    log-ratios (`studies.runtime.stats.paired_log_ratio_interval`).

    The FAMILY is every comparison returned (m of them): the intervals are at Bonferroni's level
    1 − α/m, so they hold together with probability ≥ 1 − α; ``p`` is the paired t-test's raw p-value
    and ``p_holm`` Holm's adjusted one over the family. ``verdict``: "better" (p_holm < α and ratio < 1),
    "worse" (p_holm < α, ratio > 1), "no difference resolved", or "fewer than 2 seeds". Seeds missing
    from either side, or with a non-finite or non-positive error (no logarithm), are left out of that
    pair (``pairs``: the seeds used)."""
    errors = _by_seed(rows, metric)
    chosen, seen = [], set()
    for r in summary:
        s = _setting_of(r)
        if r["loss"] == "td" or r["sweep"] == "beta" or s in seen:
            continue
        seen.add(s)
        td = errors.get((s[0], "td", "", *s[3:]))
        if td:
            chosen.append((r, s, td))
    m = len(chosen)
    out = []
    for r, s, td in chosen:
        mine = errors.get(s, {})
        seeds = sorted(k for k in set(mine) & set(td)
                       if all(math.isfinite(v) and v > 0 for v in (mine[k], td[k])))
        iv = paired_log_ratio_interval([mine[k] for k in seeds], [td[k] for k in seeds], 1 - alpha, family_size=m)
        out.append(dict(problem=r["problem"], sweep=r["sweep"], loss=r["loss"], beta=s[2], dt=r["dt"],
                        noise=r["noise"], n_paths=r["n_paths"], n_transitions=r["n_transitions"], metric=metric,
                        pairs=iv.n, ratio=iv.effect, low=iv.low, high=iv.high, level=iv.level, p=iv.p,
                        family=m))
    for row, q in zip(out, holm([row["p"] for row in out])):
        row["p_holm"] = float(q)
        row["verdict"] = ("fewer than 2 seeds" if row["pairs"] < 2 else
                          "no difference resolved" if not q < alpha else
                          "better" if row["ratio"] < 1 else "worse")
    return out


def label(row) -> str:
    """A loss with its β where it takes one: ``td``, ``beta-dtd (β=0.5)``."""
    return row["loss"] if row["beta"] in ("", None) else f"{row['loss']} (β={row['beta']:g})"


def value_table(config: ValueErrorConfig, refs: dict, curves: dict) -> list[dict]:
    """The value figure's curves, one row per problem × curve × point (s1, …, sn, value): the exact
    V ("exact (<method>)") and each loss's seed-0 fit at the reference cell, on
    studies.runtime.figures.value_points of the reference's region."""
    out = []
    for prob in config.problems:
        ref = refs.get((prob, 1.0))
        if ref is None:
            continue
        points = value_points(ref.region)
        named = {f"exact ({ref.method})": np.asarray(ref.exact(points), np.float64)}
        for loss in config.losses:
            beta = beta_of(config, loss)
            key = (prob, loss, beta, config.dt, 1.0, config.fit.n_paths)
            if key in curves:
                named[label(dict(loss=loss, beta=beta))] = curves[key][1]
        for curve, vals in named.items():
            out += [dict(problem=prob, curve=curve, **{f"s{d + 1}": float(x) for d, x in enumerate(p)},
                         value=float(v)) for p, v in zip(points, vals)]
    return out


def headline(tables) -> dict[str, object]:
    """The Δt sweep's relative L² error on the grid (geometric mean over seeds) per problem, loss and
    Δt, keyed ``"<problem> <loss> Δt=<dt>"``; with the prediction, how many of those settings agree
    with it (``"prediction agrees (Δt sweep)"``) of how many compared (``"prediction compared (Δt sweep)"``)."""
    out: dict[str, object] = {}
    for r in tables.get("summary", ()):
        if r["sweep"] == "dt":
            out[f"{r['problem']} {label(r)} Δt={float(r['dt']):g}"] = float(r["relative_grid_gmean"])
    if "comparison" in tables:
        rows = [r for r in tables["comparison"] if r["metric"] == "relative_grid" and r["sweep"] == "dt"]
        out["prediction agrees (Δt sweep)"] = sum(r["verdict"] == "agrees" for r in rows)
        out["prediction compared (Δt sweep)"] = len(rows)
    return out


def headline_sentence(tables) -> str:
    """The headline as the demo's report states it: the Δt sweep's relative L² errors (geometric mean
    over seeds) per problem and Δt, loss by loss, and how often the prediction agrees."""
    rows = [r for r in tables.get("summary", ()) if r["sweep"] == "dt"]
    parts = []
    for prob in dict.fromkeys(r["problem"] for r in rows):
        mine = [r for r in rows if r["problem"] == prob]
        by_dt = []
        for dt in dict.fromkeys(r["dt"] for r in mine):
            errors = [f"{label(r)} {format_value(float(r['relative_grid_gmean']), 3)}" for r in mine if r["dt"] == dt]
            by_dt.append(f"{listing(errors)} at Δt = {float(dt):g}")
        parts.append(f"on {prob} {'it is' if parts else 'is'} {listing(by_dt)}")
    text = ("The learned value's relative L² error against the exact value (geometric mean over seeds) "
            + ("; ".join(parts) or "was not measured (no Δt sweep)"))
    h = headline(tables)
    if "prediction compared (Δt sweep)" in h:
        text += (f"; the analyser's prediction lies inside the measured 95 % interval in "
                 f"{h['prediction agrees (Δt sweep)']} of {h['prediction compared (Δt sweep)']} settings")
    return text + "."


def disagreement(predicted: float, measured: float, low: float, high: float) -> dict:
    """How a measured error (geometric mean, 95 % interval [low, high]) stands against a prediction.

    Returns ``ratio`` = measured/predicted, ``inside`` (low ≤ predicted ≤ high) and ``verdict``:
    "agrees" (inside), "measured above" (low > predicted), "measured below" (high < predicted), or
    "not compared" when a number is missing (NaN, or no interval: fewer than two seeds).
    """
    values = (predicted, measured, low, high)
    if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in values):
        return {"ratio": math.nan, "inside": False, "verdict": "not compared"}
    ratio = measured / predicted if predicted > 0 else (math.inf if measured > 0 else math.nan)
    inside = low <= predicted <= high
    verdict = "agrees" if inside else "measured above" if low > predicted else "measured below"
    return {"ratio": float(ratio), "inside": bool(inside), "verdict": verdict}


def compare(summary: list[dict], predicted: list[dict]) -> list[dict]:
    """One row per cell of ``summary`` and metric of COLUMNS: the prediction (``predicted``, as
    :func:`predict_cells` gives it) next to the measured geometric mean and interval, with
    :func:`disagreement` and the analyser's rate, eta_max, stable and null_dim."""
    by_key = {(p["problem"], p["loss"], p["beta"], p["dt"], p["noise"]): p for p in predicted}
    out = []
    for s in summary:
        p = by_key[(s["problem"], s["loss"], s["beta"], s["dt"], s["noise"])]
        cell = {k: s[k] for k in ("problem", "sweep", "loss", "beta", "dt", "noise", "n_paths", "n_transitions",
                                  "n_seeds")}
        for col in COLUMNS:
            m, lo, hi = s[f"{col}_gmean"], s[f"{col}_low"], s[f"{col}_high"]
            out.append(dict(cell, metric=col, predicted=p[col], measured=m, measured_low=lo, measured_high=hi,
                            **disagreement(p[col], m, lo, hi),
                            **{k: p[k] for k in ("rate", "eta_max", "stable", "null_dim", "features")}))
    return out


__all__ = ["ALPHA", "COMPARED_METRIC", "PAIRING", "compare", "disagreement", "headline", "headline_sentence", "label",
           "summarise", "td_comparisons", "value_table"]
