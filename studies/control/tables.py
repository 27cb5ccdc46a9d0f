"""The control study's tables (docs/DESIGN.md §5): rows of one run from its curves and summary, the
headline, and the interval and number formatting the summary uses. No JAX, no pyplot."""

from __future__ import annotations

import math

import numpy as np

from studies.control.config import LEARNERS, Run
from studies.runtime.contract import format_value, listing
from studies.runtime.stats import mean_interval


CURVE_COLUMNS = ("regret", "regret_mean", "J_ratio", "critic_relative_onpolicy", "critic_centred_onpolicy",
                 "critic_h1_onpolicy", "action_gap", "dt_gap")
"""The quantities of ``curves.csv``."""


FINAL_COLUMNS = ("J_ratio", "regret", "regret_mean", "critic_relative_onpolicy", "critic_centred_onpolicy",
                 "critic_h1_onpolicy", "critic_relative_grid", "critic_centred_grid", "critic_h1_grid", "action_gap",
                 "action_gap_rel", "J", "J_env", "J_env_se", "dt_gap", "policy_std")
"""The per-seed columns of ``final.csv``."""


LOG_FLOOR = 1e-4
"""Non-negative quantities are averaged and banded on the log scale, floored here (a regret
within the mesh error of 0 can come out ≤ 0)."""


def log_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """Geometric mean and its Student-t interval on the log scale of non-negative ``values``
    (floored at :data:`LOG_FLOOR`; NaNs dropped): (centre, low, high), all ≥ 0."""
    from scipy import stats as st

    v = np.log(np.maximum(np.asarray(values, float)[np.isfinite(values)], LOG_FLOOR))
    if v.size == 0:
        return math.nan, math.nan, math.nan
    if v.size == 1:
        return float(np.exp(v[0])), math.nan, math.nan
    half = st.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    return float(np.exp(v.mean())), float(np.exp(v.mean() - half)), float(np.exp(v.mean() + half))


def format_log(values) -> str:
    """Geometric mean [95 % log-scale interval] of ``values`` (3 significant digits)."""
    c, lo, hi = log_interval(values)
    return f"{format_value(c, 3)} [{format_value(lo, 3)}, {format_value(hi, 3)}]" if math.isfinite(lo) else \
        format_value(c, 3)


def steps_to_threshold(x: np.ndarray, regret: np.ndarray, threshold: float) -> np.ndarray:
    """Per seed (rows of ``regret``, (seeds, P) at env steps ``x``): the first x after which the
    regret stays ≤ ``threshold`` at every later evaluation to the end of the run; inf where the last
    evaluation is above it (censored at the budget). A NaN evaluation counts as above."""
    above = ~(np.asarray(regret, float) <= threshold)  # NaN → above
    p = above.shape[1]
    # index of the last evaluation above the threshold, −1 if none: the curve stays below from the next one
    last = np.where(above.any(axis=1), p - 1 - np.argmax(above[:, ::-1], axis=1), -1)
    xs = np.asarray(x, float)
    return np.where(last < p - 1, xs[np.minimum(last + 1, p - 1)], np.inf)


def first_touch(x: np.ndarray, regret: np.ndarray, threshold: float) -> np.ndarray:
    """Per seed: the first x whose regret is ≤ ``threshold`` (it may bounce back above later); inf
    where it never is."""
    hit = np.asarray(regret) <= threshold
    first = np.where(hit.any(axis=1), np.argmax(hit, axis=1), -1)
    return np.where(first >= 0, np.asarray(x, float)[np.maximum(first, 0)], np.inf)


def ratio_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """J/J* and a 95 % interval that respects its bound J/J* ≥ 1: the Student interval of
    log(J/J* − 1) over seeds, mapped back, 1 + :func:`log_interval` of the excess. The excess
    J/J* − 1 = regret·(J_ref/J* − 1) is the normalised regret times a constant of the problem, so
    this is the regret's own log-scale interval on the ratio's axis; the centre is 1 + the
    geometric mean of the excess (an excess within mesh error of 0 is floored at LOG_FLOOR)."""
    c, lo, hi = log_interval(np.asarray(values, float) - 1.0, level)
    return 1.0 + c, 1.0 + lo, 1.0 + hi


def format_ratio(values) -> str:
    """J/J* [95 % interval] (:func:`ratio_interval`), 5 significant digits."""
    c, lo, hi = ratio_interval(values)
    return f"{format_value(c, 5)} [{format_value(lo, 5)}, {format_value(hi, 5)}]" if math.isfinite(lo) else \
        format_value(c, 5)


def median_interval(values: np.ndarray, level: float = 0.95, resamples: int = 2000, seed: int = 0) -> tuple:
    """Median of ``values`` (inf allowed: censored) and its percentile-bootstrap interval over
    seeds (order statistics, so infinities stay infinities): (median, low, high)."""
    v = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    boot = np.sort(v[rng.integers(0, v.size, (resamples, v.size))], axis=1)[:, (v.size - 1) // 2]
    med = np.sort(v)[(v.size - 1) // 2]
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return float(med), float(lo), float(hi)


def steps_text(v: float) -> str:
    """Env steps as ``steps_to_threshold.csv``'s ``per_seed`` column writes them ('> budget': censored)."""
    return "> budget" if not math.isfinite(v) else f"{v:,.0f}"


def _ids(r: Run) -> dict:
    return {"problem": r.problem, "env": r.env, "critic": r.critic}


def curve_rows(r: Run, curves: dict[str, np.ndarray]) -> list[dict]:
    """``curves.csv`` rows of one run: per quantity and x, the seeds' centre and 95 % interval
    (J_ratio: :func:`ratio_interval`, ≥ 1; dt_gap: Student; the rest: geometric, log scale) and how
    many seeds were finite."""
    rows = []
    for name in CURVE_COLUMNS:
        if name not in curves:
            continue
        for i, x in enumerate(curves["x"]):
            col = curves[name][:, i]
            col = col[np.isfinite(col)]
            if name == "J_ratio":
                centre, lo, hi = ratio_interval(col)
            elif name == "dt_gap":
                iv = mean_interval(col) if col.size > 1 else None
                centre, lo, hi = (iv.mean, iv.low, iv.high) if iv else (float(np.mean(col)) if col.size else
                                                                        math.nan, math.nan, math.nan)
            else:
                centre, lo, hi = log_interval(col)
            rows.append({**_ids(r), "quantity": name, "x": int(x), "centre": centre, "low": lo, "high": hi,
                         "n_seeds": int(col.size)})
    return rows


def final_rows(r: Run, summary: dict) -> list[dict]:
    """``final.csv`` rows of one run: one per seed, :data:`FINAL_COLUMNS` (NaN where not recorded)."""
    final = summary["final"]
    return [{**_ids(r), "seed": k, **{c: final[c][k] if c in final else math.nan for c in FINAL_COLUMNS}}
            for k in range(summary["seeds"])]


def threshold_rows(r: Run, curves: dict[str, np.ndarray], threshold: float) -> list[dict]:
    """``steps_to_threshold.csv`` rows of one run: π_k's (and PPO's μ_k's) env steps to the regret
    ``threshold`` — the first evaluation after which it stays at or below it (:func:`steps_to_threshold`),
    median over seeds with its bootstrap interval — and beside it the first touch (:func:`first_touch`)."""
    rows = []
    for which in (("regret",) if r.critic in LEARNERS else ("regret", "regret_mean")):
        steps = steps_to_threshold(curves["x"], curves[which], threshold)
        touch = first_touch(curves["x"], curves[which], threshold)
        med, lo, hi = median_interval(steps)
        t_med, t_lo, t_hi = median_interval(touch)
        rows.append({**_ids(r), "quantity": which, "threshold": threshold, "median": med, "low": lo, "high": hi,
                     "reached": int(np.isfinite(steps).sum()), "seeds": int(steps.size),
                     "per_seed": " ".join(steps_text(v) for v in steps),
                     "first_touch_median": t_med, "first_touch_low": t_lo, "first_touch_high": t_hi,
                     "first_touch_reached": int(np.isfinite(touch).sum()),
                     "first_touch_per_seed": " ".join(steps_text(v) for v in touch)})
    return rows


def info_row(r: Run, summary: dict) -> dict:
    """``run_info.csv``: what the summary quotes of a run beside its curves (NaN for the learner)."""
    return {**_ids(r), "seeds": summary["seeds"], "reference": summary.get("reference", ""),
            "exploration_regret": summary.get("exploration", {}).get("exploration_regret", math.nan),
            "evaluation_overhead": summary.get("evaluation_overhead", math.nan),
            "wall_seconds": summary.get("wall_seconds", math.nan)}


HEADLINE_QUANTITIES = ("J_ratio", "critic_relative_onpolicy")
"""What the headline quotes of every run: the mean over seeds of these final values."""


def headline(tables) -> dict[str, float]:
    """``<quantity> <critic>`` (``<quantity> <env> <critic>`` when the grid has several envs): the mean
    over seeds of the final J/J* and critic error (on-policy) of each run, from ``final.csv``."""
    final = list(tables["final"])
    several = len({r["env"] for r in final}) > 1
    groups: dict[str, list[dict]] = {}
    for r in final:
        groups.setdefault(f"{r['env']} {r['critic']}" if several else r["critic"], []).append(r)
    out: dict[str, float] = {}
    for name, rows in groups.items():
        for q in HEADLINE_QUANTITIES:
            values = [float(r[q]) for r in rows]
            if all(math.isfinite(v) for v in values):
                out[f"{q} {name}"] = sum(values) / len(values)
    return out


def headline_sentence(tables) -> str:
    """The demo's headline: per problem, the final normalised regret (the study's measure; mean over
    seeds) of each learner, and its critic's on-policy error where it has one, from ``final.csv``."""
    final = list(tables["final"])
    mean = lambda rows, q: sum(float(r[q]) for r in rows) / len(rows)  # noqa: E731
    parts = []
    for prob in dict.fromkeys(r["problem"] for r in final):
        runs = {c: [r for r in final if r["problem"] == prob and r["critic"] == c]
                for c in dict.fromkeys(r["critic"] for r in final if r["problem"] == prob)}
        regret = listing([f"{format_value(mean(rs, 'regret'), 3)} with {c}" for c, rs in runs.items()])
        critic = listing([f"{format_value(mean(rs, 'critic_relative_onpolicy'), 3)} ({c})" for c, rs in runs.items()
                          if all(math.isfinite(float(r["critic_relative_onpolicy"])) for r in rs)])
        parts.append(f"{regret} on {prob}" + (f", where the critics' relative errors against the exact V^π are {critic}"
                                              if critic else ""))
    seeds = max((len([r for r in final if (r["problem"], r["critic"]) == k])
                 for k in {(r["problem"], r["critic"]) for r in final}), default=0)
    return (f"The final normalised regret (J* − J)/(J* − J_ref) (0 at the optimum, 1 without control; mean of "
            f"{seeds} seeds) is {'; '.join(parts)}.")


__all__ = ["CURVE_COLUMNS", "curve_rows", "FINAL_COLUMNS", "final_rows", "first_touch", "format_log", "format_ratio",
           "headline", "headline_sentence", "ratio_interval",
           "HEADLINE_QUANTITIES", "info_row", "LOG_FLOOR", "log_interval", "median_interval", "steps_text",
           "steps_to_threshold", "threshold_rows"]
