"""The dimension study's tables, from its tidy rows alone (:func:`make_tables`).

- ``results``: one row per (family, d, Δt, N, method, seed), as computed;
- ``summary``: per (family, d, Δt, N, method): the geometric mean of the relative L² error over the
  seeds that produced one, with a t-interval on the log scale (DESIGN.md §4.4), the median wall time
  and peak memory, the seeds that failed and the first reason;
- ``n_to_target``: per (family, d, Δt, method): the N at which the error reaches
  :data:`~studies.dimension.config.TARGET_ERROR` (5 %): the smallest grid N whose geometric mean is
  below it, and N* interpolated log-log between the grid points around the crossing (≤ the smallest
  N, ``at_smallest_n``, where the first grid point is below it already; NaN where the
  error never reaches 5 % on the grid: ``reached`` False);
- ``cost``: per (family, d, method): median seconds and peak MB over the cells of that d;
- ``winners``: per (family, d, Δt, N): the method of smallest geometric-mean error, the runner-up, the
  ratio runner-up/winner with a paired 95 % t-interval on the per-seed log-ratios (seed k is the same
  data for both; the seeds both have), its two-sided p-value, and the Holm-adjusted p over the family
  "every winners row of this table" (``holm_p``; ``resolved`` when holm_p < 0.05);
- ``crossover``: per (family, Δt, N, d): the best model-free method (networks and least squares:
  they never estimate the SDE) against the best model-based one, the paired log-ratio interval
  (Holm over this table's rows), and per (family, Δt, N) the crossover d where model-free first
  overtakes model-based (``crossover_d``; empty: no crossover on the grid).
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
from scipy import stats as _st

from studies.dimension.config import METHODS, TARGET_ERROR
from studies.runtime.contract import listing
from studies.runtime.stats import log_interval, mean_interval

METRIC = "relative_error"


def _ok(r) -> bool:
    v = r.get(METRIC)
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0 and not r.get("failure")


def _group(rows, keys):
    out = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def holm(pvalues) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error control over the given tests); NaN stays NaN."""
    p = np.asarray(pvalues, np.float64)
    out = np.full(p.shape, np.nan)
    idx = [i for i in np.argsort(p) if np.isfinite(p[i])]
    m, running = len(idx), 0.0
    for rank, i in enumerate(idx):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def paired_log_ratio(rows_a, rows_b) -> tuple[float, float, float, float, int]:
    """mean log(error_a/error_b) over the seeds both have, its 95 % t-interval and two-sided p
    (one-sample t-test of the per-seed log-ratios against 0): (mean, low, high, p, n)."""
    a = {r["seed"]: r[METRIC] for r in rows_a if _ok(r)}
    b = {r["seed"]: r[METRIC] for r in rows_b if _ok(r)}
    common = sorted(set(a) & set(b))
    x = np.asarray([math.log(a[k] / b[k]) for k in common])
    if x.size == 0:
        return math.nan, math.nan, math.nan, math.nan, 0
    i = mean_interval(x)
    if x.size < 2:
        return i.mean, math.nan, math.nan, math.nan, int(x.size)
    sd = float(x.std(ddof=1))
    p = 0.0 if sd == 0.0 and i.mean != 0 else float(_st.ttest_1samp(x, 0.0).pvalue) if sd > 0 else 1.0
    return i.mean, i.low, i.high, p, int(x.size)


def summarise(rows) -> list[dict]:
    out = []
    for (prob, d, dt, n, m), rs in _group(rows, ("problem", "d", "dt", "n_transitions", "method")).items():
        good = [r for r in rs if _ok(r)]
        li = log_interval([r[METRIC] for r in good])
        failed = [r for r in rs if not _ok(r)]
        secs = [r["seconds"] for r in rs if isinstance(r["seconds"], (int, float)) and math.isfinite(r["seconds"])]
        mem = [r["peak_mb"] for r in rs if isinstance(r["peak_mb"], (int, float)) and math.isfinite(r["peak_mb"])]
        out.append(dict(problem=prob, d=d, dt=dt, n_transitions=n, method=m, family=METHODS[m].family,
                        seeds=len(rs), seeds_ok=len(good), error=li.mean, error_low=li.low, error_high=li.high,
                        seconds=float(np.median(secs)) if secs else math.nan,
                        peak_mb=float(np.median(mem)) if mem else math.nan, failed=len(failed),
                        failure=failed[0]["failure"] if failed else ""))
    return out


def n_to_target(summary, target: float = TARGET_ERROR) -> list[dict]:
    out = []
    for (prob, d, dt, m), rs in _group(summary, ("problem", "d", "dt", "method")).items():
        rs = sorted((r for r in rs if math.isfinite(r["error"])), key=lambda r: r["n_transitions"])
        if not rs:
            continue
        first = next((r for r in rs if r["error"] <= target), None)
        n_star = math.nan
        if first is not None:
            j = rs.index(first)
            # reached at the smallest N of the grid: N* ≤ that N, not an extrapolation below the grid
            # (a flat error curve extrapolates to any N, e.g. 6e-17 on lq d = 50 at Δt = 0.1)
            n_star = float(first["n_transitions"]) if j == 0 else _interp(rs[j - 1], first, target)
        out.append(dict(problem=prob, d=d, dt=dt, method=m, family=METHODS[m].family, target=target,
                        reached=first is not None, n_grid=first["n_transitions"] if first else math.nan,
                        n_star=n_star, at_smallest_n=first is not None and rs.index(first) == 0,
                        smallest_error=min(r["error"] for r in rs)))
    return out


def _interp(lo, hi, target) -> float:
    """N where the log-log line through two (N, error) points crosses ``target``."""
    x0, x1 = math.log(lo["n_transitions"]), math.log(hi["n_transitions"])
    y0, y1 = math.log(lo["error"]), math.log(hi["error"])
    if y1 == y0:
        return float(hi["n_transitions"])
    return float(math.exp(x0 + (math.log(target) - y0) * (x1 - x0) / (y1 - y0)))


def cost(rows) -> list[dict]:
    out = []
    for (prob, d, m), rs in _group(rows, ("problem", "d", "method")).items():
        secs = [r["seconds"] for r in rs if _ok(r)]
        mem = [r["peak_mb"] for r in rs if _ok(r)]
        out.append(dict(problem=prob, d=d, method=m, family=METHODS[m].family, fits=len(secs),
                        median_seconds=float(np.median(secs)) if secs else math.nan,
                        max_seconds=float(np.max(secs)) if secs else math.nan,
                        median_peak_mb=float(np.median(mem)) if mem else math.nan,
                        refused=sum(1 for r in rs if str(r.get("failure", "")).startswith("refused"))))
    return out


def _geo(rs) -> float:
    v = [r[METRIC] for r in rs if _ok(r)]
    return float(np.exp(np.mean(np.log(v)))) if v else math.nan


def winners(rows) -> list[dict]:
    out = []
    for (prob, d, dt, n), rs in _group(rows, ("problem", "d", "dt", "n_transitions")).items():
        by = _group(rs, ("method",))
        # a method competes where every one of its seeds produced an error
        ok = {m: v for (m,), v in by.items() if all(_ok(r) for r in v)}
        if not ok:
            continue
        ranked = sorted(ok, key=lambda m: _geo(ok[m]))
        w = ranked[0]
        row = dict(problem=prob, d=d, dt=dt, n_transitions=n, methods=len(ranked), winner=w,
                   winner_family=METHODS[w].family, error=_geo(ok[w]),
                   out_of_contest="; ".join(sorted(m for (m,) in by if m not in ok)))
        if len(ranked) > 1:
            r2 = ranked[1]
            mean, low, high, p, k = paired_log_ratio(ok[r2], ok[w])
            row.update(runner_up=r2, runner_up_family=METHODS[r2].family, runner_up_error=_geo(ok[r2]),
                       ratio=math.exp(mean), ratio_low=math.exp(low) if math.isfinite(low) else math.nan,
                       ratio_high=math.exp(high) if math.isfinite(high) else math.nan, p=p, paired_seeds=k)
        else:
            row.update(runner_up="", runner_up_family="", runner_up_error=math.nan, ratio=math.nan,
                       ratio_low=math.nan, ratio_high=math.nan, p=math.nan, paired_seeds=0)
        out.append(row)
    for r, hp in zip(out, holm([r["p"] for r in out])):
        r["holm_p"] = hp
        r["resolved"] = bool(math.isfinite(hp) and hp < 0.05)
        r["holm_family"] = f"winners: {len(out)} winner-vs-runner-up comparisons"
    return out


def _is_model_based(m) -> bool:
    return METHODS[m].family == "model-based"


def crossover(rows) -> list[dict]:
    out = []
    for (prob, d, dt, n), rs in _group(rows, ("problem", "d", "dt", "n_transitions")).items():
        by = {m: v for (m,), v in _group(rs, ("method",)).items() if all(_ok(r) for r in v)}
        free = sorted((m for m in by if not _is_model_based(m)), key=lambda m: _geo(by[m]))
        based = sorted((m for m in by if _is_model_based(m)), key=lambda m: _geo(by[m]))
        if not free or not based:
            continue
        f, b = free[0], based[0]
        mean, low, high, p, k = paired_log_ratio(by[b], by[f])  # > 0: model-free is better
        out.append(dict(problem=prob, d=d, dt=dt, n_transitions=n, best_model_free=f, model_free_error=_geo(by[f]),
                        best_model_based=b, model_based_error=_geo(by[b]), ratio_based_over_free=math.exp(mean),
                        ratio_low=math.exp(low) if math.isfinite(low) else math.nan,
                        ratio_high=math.exp(high) if math.isfinite(high) else math.nan, p=p, paired_seeds=k))
    for r, hp in zip(out, holm([r["p"] for r in out])):
        r["holm_p"] = hp
        r["model_free_better"] = bool(math.isfinite(hp) and hp < 0.05 and r["ratio_based_over_free"] > 1)
        r["model_based_better"] = bool(math.isfinite(hp) and hp < 0.05 and r["ratio_based_over_free"] < 1)
    # the crossover d of each (family, Δt, N): the smallest d from which model-free is resolved better
    # at every larger d on the grid, after a smaller d where model-based was resolved better
    for (prob, dt, n), rs in _group(out, ("problem", "dt", "n_transitions")).items():
        rs = sorted(rs, key=lambda r: r["d"])
        cross = ""
        for i, r in enumerate(rs):
            if all(x["model_free_better"] for x in rs[i:]) and any(x["model_based_better"] for x in rs[:i]):
                cross = r["d"]
                break
        for r in rs:
            r["crossover_d"] = cross
    return out


def make_tables(rows) -> dict[str, list[dict]]:
    summary = summarise(rows)
    return dict(results=list(rows), summary=summary, n_to_target=n_to_target(summary), cost=cost(rows),
                winners=winners(rows), crossover=crossover(rows))


def headline(tables) -> dict:
    """The numbers the demo and the README quote."""
    win = tables.get("winners", [])
    cross = tables.get("crossover", [])
    h: dict = {}
    if win:
        fams = defaultdict(int)
        for r in win:
            fams[r["winner_family"]] += 1
        h["cells"] = len(win)
        for f, c in sorted(fams.items()):
            h[f"won_by_{f.replace('-', '_')}"] = c
        h["resolved_after_holm"] = sum(r["resolved"] for r in win)
        top = max(win, key=lambda r: (r["d"], r["n_transitions"]))
        h["largest_cell"] = (f"{top['problem']} d={top['d']} dt={top['dt']:g} N={top['n_transitions']}: "
                             f"{top['winner']} {top['error']:.3g}"
                             + (f", x{top['ratio']:.3g} [{top['ratio_low']:.3g}, {top['ratio_high']:.3g}] "
                                f"over {top['runner_up']}" if top.get("runner_up") else ""))
    if cross:
        found = sorted({(r["problem"], r["dt"], r["n_transitions"], r["crossover_d"]) for r in cross
                        if r["crossover_d"] != ""})
        h["crossovers"] = "; ".join(f"{p} dt={dt:g} N={n}: d={d}" for p, dt, n, d in found) or "none on the grid"
        h["model_based_better_cells"] = sum(r["model_based_better"] for r in cross)
        h["model_free_better_cells"] = sum(r["model_free_better"] for r in cross)
    return h


def headline_sentence(tables) -> str:
    """The demo's headline: how many (family, d, Δt, N) cells each method family wins (resolved after
    Holm), the winner of the largest cell and its ratio to the runner-up, and the crossover."""
    win, cross = list(tables.get("winners", ())), list(tables.get("crossover", ()))
    if not win:
        return "No cell finished."
    fams = defaultdict(int)
    for r in win:
        fams[r["winner_family"]] += 1
    text = (f"Of {len(win)} cells (family × d × Δt × N), {listing([f'{f} methods win {c}' for f, c in sorted(fams.items())])}"
            f" ({sum(r['resolved'] for r in win)} of the wins are resolved after Holm)")
    top = max(win, key=lambda r: (r["d"], r["n_transitions"]))
    text += (f"; at d = {top['d']} (Δt = {top['dt']:g}, N = {top['n_transitions']:.0e}) on {top['problem']} "
             f"{top['winner']} has relative error {top['error']:.3g}").replace("e+0", "e")
    if top.get("runner_up"):
        text += f", {top['ratio']:.3g}× [{top['ratio_low']:.3g}, {top['ratio_high']:.3g}] below {top['runner_up']}"
    if cross:
        found = sorted({(r["problem"], r["dt"], r["n_transitions"], r["crossover_d"]) for r in cross if r["crossover_d"] != ""})
        text += (f"; model-based is resolved better in {sum(r['model_based_better'] for r in cross)} of {len(cross)} "
                 f"comparisons with the best model-free method and worse in {sum(r['model_free_better'] for r in cross)}, "
                 + (f"crossing over at {listing([f'd = {d} ({p}, Δt = {dt:g}, N = {n})' for p, dt, n, d in found])}"
                    if found else "with no crossover in d on the grid"))
    return text + "."


__all__ = ["cost", "crossover", "headline", "headline_sentence", "holm", "make_tables", "n_to_target", "paired_log_ratio", "summarise",
           "winners"]
