"""The sample-efficiency study's tables (docs/DESIGN.md §5): pure functions of the per-seed rows
(summary, slopes in N and Δt, the best Δt, the winners) and the headline. No JAX, no pyplot."""

from __future__ import annotations

import math

import numpy as np

from studies.runtime.stats import Interval, difference_interval, log_interval, mean_interval
from studies.sample_efficiency.config import (PREDICTED_DT_SAMPLE_SLOPE, PREDICTED_N_SLOPE, PRIMARY,
                                              SCORE_COLUMNS as COLUMNS, method)


def _group(rows, keys) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def summarise(rows: list[dict]) -> list[dict]:
    """One row per problem × method × Δt × N: geometric means of every metric over the seeds with 95 %
    t-intervals computed on the log scale, and the mean seconds per fit."""
    out = []
    for (prob, name, dt, n), rs in _group(rows, ("problem", "method", "dt", "n_transitions")).items():
        row = dict(problem=prob, method=name, family=rs[0]["family"], order=rs[0]["order"], dt=dt, n_transitions=n,
                   n_seeds=len(rs))
        for col in COLUMNS:  # both regions (whole box, inner half); a row from before has only the first
            if col not in rs[0]:
                continue
            i = log_interval([r[col] for r in rs])
            row.update({f"{col}_gmean": i.mean, f"{col}_low": i.low, f"{col}_high": i.high})
        row["seconds_per_fit"] = float(np.mean([r["seconds"] for r in rs]))
        row["n_failed"] = sum(bool(r.get("failure")) for r in rs)
        row["failure"] = next((r["failure"] for r in rs if r.get("failure")), "")
        out.append(row)
    return out


def loglog_slope(x, y, groups) -> Interval:
    """The slope of log y against log x: an ordinary least-squares slope per group (a seed), then the
    t-interval of their mean over the groups (independent seeds; points of one seed may be correlated).

    Groups with fewer than two distinct x among finite, positive y are left out."""
    x, y, groups = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(groups)
    slopes = []
    for g in dict.fromkeys(groups.tolist()):
        sel = (groups == g) & np.isfinite(y) & (y > 0) & np.isfinite(x) & (x > 0)
        lx, ly = np.log(x[sel]), np.log(y[sel])
        if np.unique(lx).size >= 2:
            slopes.append(float(np.polyfit(lx, ly, 1)[0]))
    return mean_interval(slopes)


def _n_verdict(i: Interval) -> str:
    if i.n < 2:
        return "not resolved (fewer than 2 seeds)"
    if i.low > 0:
        return "error grows with N"
    if i.high >= 0:
        return "no decrease resolved"
    if i.low <= PREDICTED_N_SLOPE <= i.high:
        return "agrees with −½"
    return "steeper than −½" if i.high < PREDICTED_N_SLOPE else "flatter than −½ (a floor)"


def n_slopes(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × Δt: the fitted slope of log error against log N (:func:`loglog_slope`, per
    seed) next to PhiBE's −½, with a verdict, and the errors at the smallest and largest N."""
    out = []
    for (prob, name, dt), rs in _group(rows, ("problem", "method", "dt")).items():
        sizes = sorted({r["n_transitions"] for r in rs})
        i = loglog_slope([r["n_transitions"] for r in rs], [r[metric] for r in rs], [r["seed"] for r in rs])
        first = log_interval([r[metric] for r in rs if r["n_transitions"] == sizes[0]]).mean
        last = log_interval([r[metric] for r in rs if r["n_transitions"] == sizes[-1]]).mean
        out.append(dict(problem=prob, method=name, family=rs[0]["family"], order=rs[0]["order"], dt=dt, metric=metric,
                        n_min=sizes[0], n_max=sizes[-1], n_points=len(sizes), slope=i.mean, slope_low=i.low,
                        slope_high=i.high, n_seeds=i.n, predicted=PREDICTED_N_SLOPE, verdict=_n_verdict(i),
                        error_at_n_min=first, error_at_n_max=last))
    return out


def _dt_verdict(i: Interval, order: int) -> str:
    if i.n < 2:
        return "not resolved (fewer than 2 seeds)"
    if i.high < 0:
        if i.low <= PREDICTED_DT_SAMPLE_SLOPE <= i.high:
            return "sample-dominated (−½)"
        return "grows as Δt falls, " + ("faster than" if i.high < PREDICTED_DT_SAMPLE_SLOPE else "slower than") + " Δt^(−½)"
    if i.low > 0:
        if i.low <= order <= i.high:
            return f"discretisation-dominated (+{order})"
        return "falls with Δt, " + ("faster" if i.low > order else "slower") + f" than Δt^{order}"
    return "no Δt dependence resolved"


def dt_slopes(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × N: the fitted slope of log error against log Δt (per seed, t-interval over
    seeds), next to −½ (sample error ∝ (NΔt)^{−1/2}) and +order (the discretisation floor)."""
    out = []
    for (prob, name, n), rs in _group(rows, ("problem", "method", "n_transitions")).items():
        if len({r["dt"] for r in rs}) < 2:
            continue
        i = loglog_slope([r["dt"] for r in rs], [r[metric] for r in rs], [r["seed"] for r in rs])
        order = rs[0]["order"]
        out.append(dict(problem=prob, method=name, family=rs[0]["family"], order=order, n_transitions=n, metric=metric,
                        slope=i.mean, slope_low=i.low, slope_high=i.high, n_seeds=i.n,
                        predicted_sample=PREDICTED_DT_SAMPLE_SLOPE, predicted_floor=float(order),
                        verdict=_dt_verdict(i, order)))
    return out


def best_dt(summary: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × method × N (with at least two Δt): the Δt of the smallest geometric-mean error (PhiBE's
    trade-off), its error and interval, the runner-up Δt, and ``resolved`` (the best's upper bound lies
    below every other Δt's lower bound). ``predicted_exponent`` = −1/(2·order+1): Δt* ∝ N^{that}."""
    out = []
    for (prob, name, n), rs in _group(summary, ("problem", "method", "n_transitions")).items():
        rs = [r for r in rs if math.isfinite(r[f"{metric}_gmean"])]
        if len(rs) < 2:
            continue
        rs = sorted(rs, key=lambda r: r[f"{metric}_gmean"])
        best, second = rs[0], rs[1]
        resolved = all(best[f"{metric}_high"] < r[f"{metric}_low"] for r in rs[1:])
        out.append(dict(problem=prob, method=name, family=best["family"], order=best["order"], n_transitions=n,
                        metric=metric, best_dt=best["dt"], error=best[f"{metric}_gmean"], low=best[f"{metric}_low"],
                        high=best[f"{metric}_high"], runner_up_dt=second["dt"],
                        runner_up_error=second[f"{metric}_gmean"], resolved=resolved,
                        dts=" ".join(f"{r['dt']:g}" for r in sorted(rs, key=lambda r: -r["dt"])),
                        predicted_exponent=-1.0 / (2 * best["order"] + 1)))
    return out


def winners(rows: list[dict], metric: str = PRIMARY) -> list[dict]:
    """Per problem × Δt × N: the method with the smallest geometric-mean error, the runner-up, the ratio
    of their geometric means (runner-up/winner) with its 95 % interval (t-interval of the per-seed log
    ratios: seed k is the same transitions for both), and ``resolved`` when that interval excludes 1."""
    out = []
    for (prob, dt, n), rs in _group(rows, ("problem", "dt", "n_transitions")).items():
        by = _group(rs, ("method",))
        # A method competes only where every seed produced an error (a failed seed, e.g. identification
        # with no row left away from the walls, rules the method out of that cell: listed in ``failed``).
        failed = sorted(m for (m,), v in by.items() if any(not (np.isfinite(r[metric]) and r[metric] > 0) for r in v))
        logs = {m: np.log([r[metric] for r in v]) for (m,), v in by.items() if m not in failed}
        if not logs:
            continue
        ranked = sorted(logs, key=lambda m: float(np.mean(logs[m])))
        w = ranked[0]
        row = dict(problem=prob, dt=dt, n_transitions=n, metric=metric, methods=len(ranked), winner=w,
                   winner_family=method(w).family, error=float(np.exp(np.mean(logs[w]))), failed="; ".join(failed))
        if len(ranked) > 1:
            r2 = ranked[1]
            d = _log_ratio(by[(r2,)], by[(w,)], metric)
            row.update(runner_up=r2, runner_up_family=method(r2).family,
                       runner_up_error=float(np.exp(np.mean(logs[r2]))), ratio=math.exp(d.mean),
                       ratio_low=math.exp(d.low), ratio_high=math.exp(d.high), resolved=bool(d.low > 0))
        else:
            row.update(runner_up="", runner_up_family="", runner_up_error=math.nan, ratio=math.nan,
                       ratio_low=math.nan, ratio_high=math.nan, resolved=False)
        best_by_family = {}
        for m in ranked:
            best_by_family.setdefault(method(m).family, m)
        row["best_per_family"] = "; ".join(f"{f}: {m} {math.exp(np.mean(logs[m])):.3g}" for f, m in best_by_family.items())
        out.append(row)
    return out


def _log_ratio(rows_a: list[dict], rows_b: list[dict], metric: str) -> Interval:
    """Interval of mean log(error_a/error_b): paired by seed where both have the same seeds (the same
    transitions, so the pairing removes the data's share of the spread), else Welch on the log errors."""
    a = {r["seed"]: r[metric] for r in rows_a if np.isfinite(r[metric]) and r[metric] > 0}
    b = {r["seed"]: r[metric] for r in rows_b if np.isfinite(r[metric]) and r[metric] > 0}
    if set(a) == set(b) and len(a) >= 2:
        return mean_interval([math.log(a[k] / b[k]) for k in sorted(a)])
    return difference_interval(np.log(list(a.values())), np.log(list(b.values())))


def make_tables(rows: list[dict]) -> dict[str, list[dict]]:
    """Every table of the study from the per-seed rows."""
    summary = summarise(rows)
    return {"results": rows, "summary": summary, "n_slopes": n_slopes(rows), "dt_slopes": dt_slopes(rows),
            "tradeoff": best_dt(summary), "winners": winners(rows)}


def headline(tables) -> dict[str, str]:
    """Winner per problem and Δt at the largest N of that problem and Δt, and by how much (ratio of the
    runner-up's geometric-mean relative error to the winner's, 95 % interval)."""
    out = {}
    win = list(tables.get("winners", ()))
    for (prob, dt), rs in _group(win, ("problem", "dt")).items():
        r = max(rs, key=lambda r: r["n_transitions"])
        text = f"{r['winner']} {r['error']:.3g} at N={r['n_transitions']:.0e}".replace("e+0", "e")
        if r["runner_up"]:
            text += (f", {r['ratio']:.3g}× [{r['ratio_low']:.3g}, {r['ratio_high']:.3g}] below {r['runner_up']} "
                     f"({r['runner_up_error']:.3g})" + ("" if r["resolved"] else ", not resolved"))
        out[f"{prob} Δt={float(dt):g}"] = text
    return out


def headline_sentence(tables) -> str:
    """The demo's headline: per problem and Δt, the winner at the largest N (its geometric-mean
    relative L² error) and its ratio to the runner-up with the 95 % interval, from ``winners.csv``."""
    parts = []
    for (prob, dt), rs in _group(list(tables.get("winners", ())), ("problem", "dt")).items():
        r = max(rs, key=lambda r: r["n_transitions"])
        text = (f"on {prob} at Δt = {float(dt):g} with N = {r['n_transitions']:.0e} transitions {r['winner']} has "
                f"the smallest relative error, {r['error']:.3g}").replace("e+0", "e")
        if r["runner_up"]:
            text += (f", {r['ratio']:.3g}× [{r['ratio_low']:.3g}, {r['ratio_high']:.3g}] below "
                     f"{r['runner_up']}'s {r['runner_up_error']:.3g}" + ("" if r["resolved"] else " (not resolved)"))
        parts.append(text)
    text = "; ".join(parts) or "no method finished"
    return text[0].upper() + text[1:] + "."


__all__ = ["best_dt", "dt_slopes", "headline", "headline_sentence", "loglog_slope", "make_tables", "n_slopes", "summarise", "winners"]
